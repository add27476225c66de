//! The paper's generic constraints g(x, u) ≤ 0 (eq. 5e) in the MPC: linear constraints on outputs
//! and inputs from the objective JSON and constraint callbacks (Rust and C), enforced by the
//! augmented Lagrangian. Checked against an independently solved dense QP on the linear plant,
//! against each other (a callback equals its JSON twin), by finite differences of the
//! augmented-Lagrangian terms, and with hostile callbacks through the C ABI.

use crate::common;

use std::ffi::{c_int, c_void, CString};
use std::ptr::null_mut;
use std::sync::{mpsc, Arc, Mutex};
use std::time::Duration;

use common::{random_linear, Rng};
use diffmpc::control::mpc::{Mpc, MpcOptions, MpcSolver};
use diffmpc::control::objective::{ConstraintFunction, Objective};
use diffmpc::control::SolveStatus;
use diffmpc::ffi::boundary::last_error;
use diffmpc::ffi::mpc::*;
use diffmpc::ffi::plant::*;
use diffmpc::ffi::status::*;
use diffmpc::linear::LinearPlant;
use diffmpc::{Dims, Plant, Result};
use nalgebra::{DMatrix, DVector};
use DmpcStatus::*;

/// Prediction matrices of y_{0..N-1} = Φ x0 + Γ U from A, B, C, D by their definition
/// (independent of the library's rollout): y_k = C A^k x0 + Σ_{j<k} C A^{k-1-j} B u_j + D u_k.
fn prediction(
    m: &(DMatrix<f64>, DMatrix<f64>, DMatrix<f64>, DMatrix<f64>),
    n: usize,
) -> (DMatrix<f64>, DMatrix<f64>) {
    let (a, b, c, d) = m;
    let (nx, nu, ny) = (a.nrows(), b.ncols(), c.nrows());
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

/// A, B, C, D read back through the plant's JVP in unit directions.
fn matrices(plant: &LinearPlant) -> (DMatrix<f64>, DMatrix<f64>, DMatrix<f64>, DMatrix<f64>) {
    let mut p = plant.clone();
    let dims = p.dims();
    let (nx, nu, ny) = (dims.nx, dims.nu, dims.ny);
    let theta = p.nominal_theta();
    let zt = vec![0.0; dims.ntheta];
    let (mut a, mut b, mut c, mut d) = (
        DMatrix::zeros(nx, nx),
        DMatrix::zeros(nx, nu),
        DMatrix::zeros(ny, nx),
        DMatrix::zeros(ny, nu),
    );
    let (mut xn, mut yd) = (vec![0.0; nx], vec![0.0; ny]);
    let (zx, zu) = (vec![0.0; nx], vec![0.0; nu]);
    for j in 0..nx {
        let mut e = vec![0.0; nx];
        e[j] = 1.0;
        p.step_jvp(&zx, &zu, &theta, &e, &zu, &zt, &mut xn, &mut yd)
            .unwrap();
        a.set_column(j, &DVector::from_column_slice(&xn));
        c.set_column(j, &DVector::from_column_slice(&yd));
    }
    for j in 0..nu {
        let mut e = vec![0.0; nu];
        e[j] = 1.0;
        p.step_jvp(&zx, &zu, &theta, &zx, &e, &zt, &mut xn, &mut yd)
            .unwrap();
        b.set_column(j, &DVector::from_column_slice(&xn));
        d.set_column(j, &DVector::from_column_slice(&yd));
    }
    (a, b, c, d)
}

/// The constrained optimum by brute force over active sets (every subset of at most n rows of
/// A U ≥ b: the KKT system, kept if primal and dual feasible). Independent of the library's QP.
fn brute_force_qp(
    h: &DMatrix<f64>,
    f: &DVector<f64>,
    a: &DMatrix<f64>,
    b: &DVector<f64>,
) -> DVector<f64> {
    let (n, m) = (h.nrows(), a.nrows());
    let mut best: Option<(f64, DVector<f64>)> = None;
    fn visit(
        start: usize,
        m: usize,
        max: usize,
        s: &mut Vec<usize>,
        out: &mut dyn FnMut(&[usize]),
    ) {
        out(s);
        if s.len() == max {
            return;
        }
        for i in start..m {
            s.push(i);
            visit(i + 1, m, max, s, out);
            s.pop();
        }
    }
    visit(0, m, n, &mut vec![], &mut |active: &[usize]| {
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

/// The finite-horizon problem of the MPC on a random linear plant: J = (1/N) Σ ‖y_k − r‖² +
/// λ Σ ‖Δu_k‖² = ½ Uᵀ H U + fᵀ U + const, with its prediction matrices.
struct Problem {
    plant: LinearPlant,
    x0: Vec<f64>,
    u_prev: Vec<f64>,
    reference: Vec<f64>,
    smooth: f64,
    n: usize,
    hessian: DMatrix<f64>,
    linear: DVector<f64>,
    free: DVector<f64>,
    gamma: DMatrix<f64>,
}

fn problem(seed: u64, nx: usize, nu: usize, ny: usize, n: usize) -> Problem {
    let mut rng = Rng(seed);
    let mut plant = random_linear(&mut rng, nx, nu, ny);
    let x0 = plant.initial_state().unwrap();
    let (phi, gamma) = prediction(&matrices(&plant), n);
    let reference = rng.vector(ny, -1.0, 1.0);
    let u_prev = rng.vector(nu, -0.5, 0.5);
    let smooth = 0.05;
    let r = DVector::from_iterator(n * ny, (0..n * ny).map(|i| reference[i % ny]));
    let free = &phi * DVector::from_column_slice(&x0);
    let mut s = DMatrix::<f64>::identity(n * nu, n * nu);
    for i in nu..n * nu {
        s[(i, i - nu)] = -1.0;
    }
    let mut s0 = DVector::zeros(n * nu);
    for j in 0..nu {
        s0[j] = u_prev[j];
    }
    let inv_n = 1.0 / n as f64;
    let hessian = gamma.transpose() * &gamma * (2.0 * inv_n) + s.transpose() * &s * (2.0 * smooth);
    let linear =
        gamma.transpose() * (&free - &r) * (2.0 * inv_n) - s.transpose() * s0 * (2.0 * smooth);
    Problem {
        plant,
        x0,
        u_prev,
        reference,
        smooth,
        n,
        hessian,
        linear,
        free,
        gamma,
    }
}

impl Problem {
    fn objective_json(&self, constraints: &str) -> String {
        let ny = self.reference.len();
        let outputs: Vec<String> = (0..ny).map(|i| i.to_string()).collect();
        let reference: Vec<String> = self.reference.iter().map(|r| format!("{r:e}")).collect();
        format!(
            r#"{{"terms":[{{"type":"track","outputs":[{}],"reference":[{}]}},{{"type":"smooth","weight":{:e}}}],
               "constraints":[{constraints}]}}"#,
            outputs.join(","),
            reference.join(","),
            self.smooth
        )
    }

    /// z_k = a_y·y_k + a_u·u_k as an affine function of U: (row of length N·nu, offset).
    fn stage_row(&self, a_y: &[f64], a_u: &[f64], k: usize) -> (Vec<f64>, f64) {
        let (ny, nu) = (a_y.len(), a_u.len());
        let mut row = vec![0.0; self.n * nu];
        let mut offset = 0.0;
        for (o, a) in a_y.iter().enumerate() {
            offset += a * self.free[k * ny + o];
            for (j, r) in row.iter_mut().enumerate() {
                *r += a * self.gamma[(k * ny + o, j)];
            }
        }
        for (j, a) in a_u.iter().enumerate() {
            row[k * nu + j] += a;
        }
        (row, offset)
    }

    fn options(&self) -> MpcOptions {
        MpcOptions {
            horizon: self.n,
            solver: MpcSolver::ProjectedQuasiNewton,
            max_iterations: 300,
            learning_rate: 0.1,
            tolerance: 1e-12,
            constraint_tolerance: 1e-10,
            max_outer_iterations: 40,
            warm_start: false,
            ..MpcOptions::default()
        }
    }
}

fn list(v: &[f64]) -> String {
    v.iter()
        .map(|x| format!("{x:e}"))
        .collect::<Vec<_>>()
        .join(",")
}

// The coupled constraint of the tests: output 0 against output 1 and both inputs.
const A_Y: [f64; 2] = [1.0, -0.5];
const A_U: [f64; 2] = [0.4, 0.3];
const B_U: [f64; 2] = [1.0, -1.0];

#[test]
fn linear_coupled_constraints_match_an_independent_qp() {
    let p = problem(7, 3, 2, 2, 4);
    let n = p.n;
    let unconstrained = p.hessian.clone().cholesky().unwrap().solve(&(-&p.linear));
    // Constraint 1, every stage: a_y·y_k + a_u·u_k ≤ upper, cut into the unconstrained optimum.
    let z: Vec<f64> = (0..n)
        .map(|k| {
            let (row, offset) = p.stage_row(&A_Y, &A_U, k);
            offset
                + row
                    .iter()
                    .zip(unconstrained.iter())
                    .map(|(a, b)| a * b)
                    .sum::<f64>()
        })
        .collect();
    let (z_max, z_min) = z
        .iter()
        .fold((f64::MIN, f64::MAX), |(a, b), v| (a.max(*v), b.min(*v)));
    let upper = z_max - 0.4 * (z_max - z_min);
    // Constraint 2, an input-only lower limit at stages 0 and 2: u0 − u1 ≥ lower.
    let w: Vec<f64> = [0, 2]
        .iter()
        .map(|&k| unconstrained[2 * k] - unconstrained[2 * k + 1])
        .collect();
    let lower = w.iter().fold(f64::MIN, |a, v| a.max(*v)) + 0.1;
    // Rows A U ≥ b of the independent QP.
    let mut rows: Vec<(Vec<f64>, f64)> = vec![];
    for k in 0..n {
        let (row, offset) = p.stage_row(&A_Y, &A_U, k);
        rows.push((row.iter().map(|v| -v).collect(), -(upper - offset)));
    }
    for k in [0, 2] {
        let (row, offset) = p.stage_row(&[0.0, 0.0], &B_U, k);
        rows.push((row, lower - offset));
    }
    let a = DMatrix::from_fn(rows.len(), n * 2, |i, j| rows[i].0[j]);
    let b = DVector::from_iterator(rows.len(), rows.iter().map(|r| r.1));
    let exact = brute_force_qp(&p.hessian, &p.linear, &a, &b);
    let slack = &a * &exact - &b;
    assert!(slack.min().abs() < 1e-9, "a constraint must bind: {slack}");
    assert!(
        (0..n).any(|k| slack[k].abs() < 1e-9) && slack.rows(n, 2).min().abs() < 1e-9,
        "both constraints must bind somewhere: {slack}"
    );

    let json = p.objective_json(&format!(
        r#"{{"a_y":[{}],"a_u":[{}],"upper":{upper:e}}},
           {{"a_u":[{}],"lower":{lower:e},"steps":[0,2]}}"#,
        list(&A_Y),
        list(&A_U),
        list(&B_U)
    ));
    let objective = Objective::from_json(&json, 2, 2).unwrap();
    assert_eq!(objective.constraint_count(n), n + 2);
    let mut mpc = Mpc::new(Box::new(p.plant.clone()), p.options(), objective).unwrap();
    // A mixed set under the SQP: the input-only constraint became polytope rows, the
    // output-coupled one stays with the augmented Lagrangian.
    assert_eq!(mpc.objective_mut().constraint_count(n), n);
    let s = mpc
        .solve(&p.x0, &p.plant.nominal_theta(), &p.u_prev)
        .unwrap();
    assert_eq!(s.info.status, SolveStatus::Converged, "{:?}", s.info);
    // The library's violation, and an independent one from the QP's rows.
    assert!(s.info.max_constraint_violation <= 1e-9, "{:?}", s.info);
    let plan = DVector::from_column_slice(mpc.plan());
    let violation = (&a * &plan - &b).map(|v| (-v).max(0.0)).max();
    assert!(
        violation <= 1e-9,
        "violation by the QP's rows {violation:e}"
    );
    for (k, (u, e)) in mpc.plan().iter().zip(exact.iter()).enumerate() {
        assert!((u - e).abs() <= 1e-6, "entry {k}: {u} vs QP {e}");
    }
}

/// The linear plant, recording every input it is stepped with (each stage of each evaluated plan).
#[derive(Clone)]
struct Recording {
    plant: LinearPlant,
    inputs: Arc<Mutex<Vec<Vec<f64>>>>,
}

impl Plant for Recording {
    fn kind(&self) -> &'static str {
        "recording"
    }
    fn dims(&self) -> Dims {
        self.plant.dims()
    }
    fn nominal_input(&self) -> Vec<f64> {
        self.plant.nominal_input()
    }
    fn nominal_theta(&self) -> Vec<f64> {
        self.plant.nominal_theta()
    }
    fn initial_state(&mut self) -> Result<Vec<f64>> {
        self.plant.initial_state()
    }
    fn step(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        x_next: &mut [f64],
        y: &mut [f64],
    ) -> Result<()> {
        self.inputs.lock().unwrap().push(u.to_vec());
        self.plant.step(x, u, theta, x_next, y)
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
        self.plant
            .step_vjp(x, u, theta, x_next_bar, y_bar, x_bar, u_bar, theta_bar)
    }
    fn clone_box(&self) -> Box<dyn Plant> {
        Box::new(self.clone())
    }
}

// Input-only constraints of the SQP tests: u0 + u1 ≤ upper at every stage, u0 − u1 ≥ lower at
// stages 1 and 3.
const SUM_U: [f64; 2] = [1.0, 1.0];

/// (upper, lower) cut into the unconstrained optimum of `p`, so both bind.
fn binding_input_bounds(p: &Problem) -> (f64, f64) {
    let unconstrained = p.hessian.clone().cholesky().unwrap().solve(&(-&p.linear));
    let sums: Vec<f64> = (0..p.n)
        .map(|k| unconstrained[2 * k] + unconstrained[2 * k + 1])
        .collect();
    let (s_max, s_min) = sums
        .iter()
        .fold((f64::MIN, f64::MAX), |(a, b), v| (a.max(*v), b.min(*v)));
    let differences: Vec<f64> = [1, 3]
        .iter()
        .map(|&k| unconstrained[2 * k] - unconstrained[2 * k + 1])
        .collect();
    let d_max = differences.iter().fold(f64::MIN, |a, v| a.max(*v));
    (s_max - 0.4 * (s_max - s_min), d_max + 0.1)
}

#[test]
fn the_sqp_holds_input_only_constraints_exactly_with_feasible_iterates() {
    let p = problem(13, 3, 2, 2, 5);
    let n = p.n;
    let (upper, lower) = binding_input_bounds(&p);
    // The independent QP's rows A U ≥ b.
    let mut rows: Vec<(Vec<f64>, f64)> = vec![];
    for k in 0..n {
        let (row, _) = p.stage_row(&[0.0, 0.0], &SUM_U, k);
        rows.push((row.iter().map(|v| -v).collect(), -upper));
    }
    for k in [1, 3] {
        let (row, _) = p.stage_row(&[0.0, 0.0], &B_U, k);
        rows.push((row, lower));
    }
    let a = DMatrix::from_fn(rows.len(), n * 2, |i, j| rows[i].0[j]);
    let b = DVector::from_iterator(rows.len(), rows.iter().map(|r| r.1));
    let exact = brute_force_qp(&p.hessian, &p.linear, &a, &b);
    let slack = &a * &exact - &b;
    assert!(
        (0..n).any(|k| slack[k].abs() < 1e-9) && slack.rows(n, 2).min().abs() < 1e-9,
        "both constraints must bind somewhere: {slack}"
    );
    let json = p.objective_json(&format!(
        r#"{{"a_u":[{}],"upper":{upper:e}}},
           {{"a_y":[0,0],"a_u":[{}],"lower":{lower:e},"steps":[1,3]}}"#,
        list(&SUM_U),
        list(&B_U)
    ));
    // Another solver keeps them in the augmented Lagrangian's list.
    let adam = MpcOptions {
        solver: MpcSolver::AdamBacktracking,
        ..p.options()
    };
    let objective = Objective::from_json(&json, 2, 2).unwrap();
    let mut other = Mpc::new(Box::new(p.plant.clone()), adam, objective).unwrap();
    assert_eq!(other.objective_mut().constraint_count(n), n + 2);

    let inputs = Arc::new(Mutex::new(Vec::new()));
    let plant = Recording {
        plant: p.plant.clone(),
        inputs: inputs.clone(),
    };
    let objective = Objective::from_json(&json, 2, 2).unwrap();
    let mut mpc = Mpc::new(Box::new(plant), p.options(), objective).unwrap();
    assert_eq!(mpc.objective_mut().constraint_count(n), 0);
    let s = mpc
        .solve(&p.x0, &p.plant.nominal_theta(), &p.u_prev)
        .unwrap();
    assert_eq!(s.info.status, SolveStatus::Converged, "{:?}", s.info);
    assert!(s.info.max_constraint_violation <= 1e-12, "{:?}", s.info);
    let plan = DVector::from_column_slice(mpc.plan());
    let violation = (&a * &plan - &b).map(|v| (-v).max(0.0)).max();
    assert!(
        violation <= 1e-12,
        "violation by the QP's rows {violation:e}"
    );
    let worst = mpc
        .plan()
        .iter()
        .zip(exact.iter())
        .fold(0.0f64, |m, (u, e)| m.max((u - e).abs()));
    eprintln!("sqp vs independent QP: {worst:e}, violation {violation:e}");
    assert!(worst <= 1e-9, "largest difference from the QP {worst:e}");
    // Every plan the solver evaluated (start, line-search trials, iterates) was feasible: the
    // every-stage row holds for every input the plant was stepped with.
    let inputs = inputs.lock().unwrap();
    assert!(inputs.len() >= 2 * n, "{} steps recorded", inputs.len());
    for (i, u) in inputs.iter().enumerate() {
        assert!(u[0] + u[1] <= upper + 1e-12, "step {i}: {u:?}");
    }
}

#[test]
fn an_empty_input_polytope_is_a_clear_error_of_the_sqp() {
    // |u_j| ≤ 1 cannot meet u0 + u1 ≥ 3.
    let p = problem(17, 3, 2, 2, 4);
    let json = p.objective_json(r#"{"a_u":[1,1],"lower":3,"steps":[2]}"#);
    let objective = Objective::from_json(&json, 2, 2).unwrap();
    let mut mpc = Mpc::new(Box::new(p.plant.clone()), p.options(), objective).unwrap();
    mpc.set_bounds(&[-1.0, -1.0], &[1.0, 1.0], &[f64::INFINITY; 2])
        .unwrap();
    let error = mpc
        .solve(&p.x0, &p.plant.nominal_theta(), &[0.0, 0.0])
        .unwrap_err();
    let message = error.to_string();
    assert!(
        matches!(error, diffmpc::Error::InvalidArgument(_)) && message.contains("admit no"),
        "{message}"
    );
    // Feasible again once the bound moves inside the box: u0 + u1 ≥ 1.5 at stage 2.
    mpc.objective_mut()
        .set_linear_constraint_bounds(0, 1.5, f64::INFINITY)
        .unwrap();
    let s = mpc
        .solve(&p.x0, &p.plant.nominal_theta(), &[0.0, 0.0])
        .unwrap();
    let plan = mpc.plan();
    assert!(plan[4] + plan[5] >= 1.5 - 1e-12, "{plan:?}");
    assert!(s.info.max_constraint_violation <= 1e-12, "{:?}", s.info);
}

#[test]
fn moved_linear_constraint_bounds_equal_a_fresh_controller_and_survive_save_and_restore() {
    // An input-only constraint (polytope rows of the SQP) and an output-coupled one (augmented
    // Lagrangian), both moved at run time.
    let p = problem(19, 3, 2, 2, 5);
    let theta = p.plant.nominal_theta();
    let (upper, _) = binding_input_bounds(&p);
    let coupled = binding_upper(&p);
    let json = |sum_upper: f64, coupled_upper: f64| {
        p.objective_json(&format!(
            r#"{{"a_u":[{}],"upper":{sum_upper:e}}},
               {{"a_y":[{}],"a_u":[{}],"upper":{coupled_upper:e},"lower":-50}}"#,
            list(&SUM_U),
            list(&A_Y),
            list(&A_U)
        ))
    };
    let controller = |text: &str| {
        let objective = Objective::from_json(text, 2, 2).unwrap();
        Mpc::new(Box::new(p.plant.clone()), p.options(), objective).unwrap()
    };
    let (new_sum, new_coupled) = (upper - 0.05, coupled - 0.02);
    let mut moved = controller(&json(upper + 1.0, coupled + 1.0));
    let first = moved.solve(&p.x0, &theta, &p.u_prev).unwrap();
    let objective = moved.objective_mut();
    objective
        .set_linear_constraint_bounds(0, f64::NEG_INFINITY, new_sum)
        .unwrap();
    objective
        .set_linear_constraint_bounds(1, -50.0, new_coupled)
        .unwrap();
    let s = moved.solve(&p.x0, &theta, &p.u_prev).unwrap();
    let mut fresh = controller(&json(new_sum, new_coupled));
    let f = fresh.solve(&p.x0, &theta, &p.u_prev).unwrap();
    assert_eq!(s.info.status, SolveStatus::Converged, "{:?}", s.info);
    assert!(s.info.max_constraint_violation <= 1e-9, "{:?}", s.info);
    assert_ne!(first.u_apply, s.u_apply, "the move must change the plan");
    assert_eq!(moved.plan(), fresh.plan());
    assert_eq!(s.info.iterations, f.info.iterations);
    // A controller built with the old bounds takes the moved ones from the snapshot.
    let blob = moved.save();
    let mut restored = controller(&json(upper + 1.0, coupled + 1.0));
    restored.restore(&blob).unwrap();
    assert_eq!(
        restored.objective_mut().linear_constraint_bounds(0),
        Some((f64::NEG_INFINITY, new_sum))
    );
    let r = restored.solve(&p.x0, &theta, &p.u_prev).unwrap();
    let again = moved.solve(&p.x0, &theta, &p.u_prev).unwrap();
    assert_eq!(restored.plan(), moved.plan());
    assert_eq!(r.info.iterations, again.info.iterations);
    // The rows are structure: a controller with another a_u refuses the blob.
    let other = p.objective_json(&format!(
        r#"{{"a_u":[1,2],"upper":{upper:e}}},
           {{"a_y":[{}],"a_u":[{}],"upper":{coupled:e},"lower":-50}}"#,
        list(&A_Y),
        list(&A_U)
    ));
    assert!(controller(&other).restore(&blob).is_err());
}

/// The JSON constraint `a_y·y_k + a_u·u_k ≤ upper` at every stage, as a callback.
struct Twin {
    upper: f64,
    horizon: usize,
}

impl ConstraintFunction for Twin {
    fn count(&self) -> usize {
        self.horizon
    }

    fn value(&mut self, y: &[f64], u: &[f64], horizon: usize, g: &mut [f64]) -> Result<()> {
        for k in 0..horizon {
            // Summed in the library's order (a_y·y_k, then a_u·u_k), so the twins agree bit for bit.
            g[k] = (A_Y[0] * y[2 * k] + A_Y[1] * y[2 * k + 1])
                + (A_U[0] * u[2 * k] + A_U[1] * u[2 * k + 1])
                - self.upper;
        }
        Ok(())
    }

    fn vjp(
        &mut self,
        _y: &[f64],
        _u: &[f64],
        horizon: usize,
        lambda: &[f64],
        y_bar: &mut [f64],
        u_bar: &mut [f64],
    ) -> Result<()> {
        for k in 0..horizon {
            for j in 0..2 {
                y_bar[2 * k + j] = lambda[k] * A_Y[j];
                u_bar[2 * k + j] = lambda[k] * A_U[j];
            }
        }
        Ok(())
    }
}

fn binding_upper(p: &Problem) -> f64 {
    let unconstrained = p.hessian.clone().cholesky().unwrap().solve(&(-&p.linear));
    let z: Vec<f64> = (0..p.n)
        .map(|k| {
            let (row, offset) = p.stage_row(&A_Y, &A_U, k);
            offset
                + row
                    .iter()
                    .zip(unconstrained.iter())
                    .map(|(a, b)| a * b)
                    .sum::<f64>()
        })
        .collect();
    let (z_max, z_min) = z
        .iter()
        .fold((f64::MIN, f64::MAX), |(a, b), v| (a.max(*v), b.min(*v)));
    z_max - 0.4 * (z_max - z_min)
}

#[test]
fn a_constraint_callback_gives_the_result_of_its_json_twin() {
    let p = problem(11, 3, 2, 2, 5);
    let upper = binding_upper(&p);
    let json = p.objective_json(&format!(
        r#"{{"a_y":[{}],"a_u":[{}],"upper":{upper:e}}}"#,
        list(&A_Y),
        list(&A_U)
    ));
    let theta = p.plant.nominal_theta();
    let run = |objective: Objective| {
        let mut mpc = Mpc::new(Box::new(p.plant.clone()), p.options(), objective).unwrap();
        let s = mpc.solve(&p.x0, &theta, &p.u_prev).unwrap();
        (mpc.plan().to_vec(), s.info)
    };
    let (json_plan, json_info) = run(Objective::from_json(&json, 2, 2).unwrap());
    let mut with_callback = Objective::from_json(&p.objective_json(""), 2, 2).unwrap();
    with_callback
        .add_constraint(Box::new(Twin {
            upper,
            horizon: p.n,
        }))
        .unwrap();
    let (cb_plan, cb_info) = run(with_callback);
    assert_eq!(json_info.status, SolveStatus::Converged, "{json_info:?}");
    assert_eq!(cb_info.status, SolveStatus::Converged, "{cb_info:?}");
    assert!(cb_info.max_constraint_violation <= 1e-9, "{cb_info:?}");
    // The same numbers in the same order: the same iterates, bit for bit.
    assert_eq!(json_plan, cb_plan);
    assert_eq!(json_info.iterations, cb_info.iterations);
}

#[test]
fn augmented_lagrangian_terms_match_central_differences() {
    let (ny, nu, n) = (2, 2, 4);
    let json = format!(
        r#"{{"output_scale":[2.0, 0.5],
            "terms":[{{"type":"track","outputs":"all","reference":[0.1,-0.2]}},
                     {{"type":"hard_upper","outputs":[1],"bound":0.05}}],
            "constraints":[{{"a_y":[{}],"a_u":[{}],"upper":0.02,"lower":-0.03}},
                           {{"a_u":[{}],"lower":0.01,"steps":[1,3]}}]}}"#,
        list(&A_Y),
        list(&A_U),
        list(&B_U)
    );
    let mut objective = Objective::from_json(&json, ny, nu).unwrap();
    objective
        .add_constraint(Box::new(Twin {
            upper: -0.01,
            horizon: n,
        }))
        .unwrap();
    let count = objective.constraint_count(n);
    assert_eq!(count, n + 2 * n + 2 + n);
    let mut rng = Rng(5);
    let multipliers = rng.vector(count, 0.0, 2.0);
    objective.set_augmented_lagrangian(&multipliers, 7.0);
    let (y, u, u_prev) = (
        rng.vector(n * ny, -0.5, 0.5),
        rng.vector(n * nu, -0.5, 0.5),
        vec![0.0; nu],
    );
    let (mut y_bar, mut u_bar) = (vec![0.0; n * ny], vec![0.0; n * nu]);
    let e = objective
        .evaluate(&y, &u, &u_prev, &mut y_bar, &mut u_bar)
        .unwrap();
    assert_eq!(e.constraint_values.len(), count);
    // Some constraints active, some not: the test crosses both branches of max(0, ·).
    let active = e
        .constraint_values
        .iter()
        .zip(&multipliers)
        .filter(|(g, l)| **g + **l / 7.0 > 0.0)
        .count();
    assert!(active > 0 && active < count, "{active} of {count} active");
    let mut loss = |y: &[f64], u: &[f64]| {
        let (mut a, mut b) = (vec![0.0; n * ny], vec![0.0; n * nu]);
        objective
            .evaluate(y, u, &u_prev, &mut a, &mut b)
            .unwrap()
            .loss
    };
    // h = 1e-6: central differences of a C¹ piecewise quadratic are exact up to ~h² and round-off
    // (~1e-10 relative); no random point lies within h of a kink of max(0, ·).
    let h = 1e-6;
    for (x, g, which) in [(&y, &y_bar, "y"), (&u, &u_bar, "u")] {
        for i in 0..x.len() {
            let mut plus = x.clone();
            let mut minus = x.clone();
            plus[i] += h;
            minus[i] -= h;
            let fd = if which == "y" {
                (loss(&plus, &u) - loss(&minus, &u)) / (2.0 * h)
            } else {
                (loss(&y, &plus) - loss(&y, &minus)) / (2.0 * h)
            };
            let err = (fd - g[i]).abs() / g[i].abs().max(1.0);
            assert!(err < 1e-6, "∂J/∂{which}[{i}]: analytic {} vs FD {fd}", g[i]);
        }
    }
}

#[test]
fn malformed_linear_constraints_are_config_errors_naming_the_entry() {
    let cases = [
        (
            r#"{"a_y":[1.0],"upper":1}"#,
            "constraints[0].a_y: has 1 values, expected 2",
        ),
        (r#"{"a_u":[1.0,0.0]}"#, "needs \"upper\", \"lower\" or both"),
        (r#"{"a_u":[0.0,0.0],"upper":1}"#, "constrains nothing"),
        (
            r#"{"a_u":[1.0,0.0],"upper":1,"lower":2}"#,
            "lower = 2 is above upper = 1",
        ),
        (
            r#"{"a_u":[1.0,0.0],"upper":1,"steps":[0.5]}"#,
            "steps[0]: 0.5 is not a stage index",
        ),
        (
            r#"{"a_u":[1.0,0.0],"upper":1,"steps":[1,1]}"#,
            "listed twice",
        ),
        (r#"{"a_u":[1.0,0.0],"upper":1,"weight":2}"#, "weight"),
    ];
    for (constraint, needle) in cases {
        let json = format!(r#"{{"terms":[{{"type":"smooth"}}],"constraints":[{constraint}]}}"#);
        let message = Objective::from_json(&json, 2, 2).err().unwrap().to_string();
        assert!(message.contains(needle), "{constraint}: {message}");
    }
    // A stage beyond the horizon is refused when the controller is made.
    let json =
        r#"{"terms":[{"type":"smooth"}],"constraints":[{"a_u":[1,0],"upper":1,"steps":[5]}]}"#;
    let plant = random_linear(&mut Rng(1), 2, 2, 2);
    let objective = Objective::from_json(json, 2, 2).unwrap();
    let options = MpcOptions {
        horizon: 5,
        ..MpcOptions::default()
    };
    let message = Mpc::new(Box::new(plant), options, objective)
        .err()
        .unwrap()
        .to_string();
    assert!(
        message.contains("stage 5 is outside the horizon of 5"),
        "{message}"
    );
}

// ---- the C ABI ----

const LINEAR: &str = r#"{"kind": "linear",
  "A": [[1.0, 0.1], [-0.2, 0.9]], "B": [[0.0, 0.05], [0.1, 0.02]], "C": [[1.0, 0.0], [0.3, 1.0]],
  "x0": [1.0, -0.5]}"#;
const HORIZON: usize = 5;
const C_UPPER: f64 = 0.6;

fn c_objective(constraints: &str) -> CString {
    CString::new(format!(
        r#"{{"terms":[{{"type":"track","outputs":"all","reference":[1.5,0.5]}},
                      {{"type":"smooth","weight":0.01}}],"constraints":[{constraints}]}}"#
    ))
    .unwrap()
}

/// What the hostile callbacks do.
#[derive(Clone, Copy, PartialEq)]
enum Behaviour {
    Honest,
    NanValue,
    NanVjp,
    Fail,
    Reenter,
}

struct CState {
    behaviour: Behaviour,
    mpc: *mut DmpcMpc,
    inner_status: Option<DmpcStatus>,
}

unsafe extern "C" fn c_value(
    y: *const f64,
    ny: usize,
    u: *const f64,
    nu: usize,
    horizon: usize,
    g: *mut f64,
    m: usize,
    user_data: *mut c_void,
) -> c_int {
    let state = unsafe { &mut *(user_data as *mut CState) };
    let (y, u) = unsafe {
        (
            std::slice::from_raw_parts(y, ny),
            std::slice::from_raw_parts(u, nu),
        )
    };
    let g = unsafe { std::slice::from_raw_parts_mut(g, m) };
    assert_eq!((ny, nu, m), (2 * horizon, 2 * horizon, horizon));
    for k in 0..horizon {
        g[k] = (A_Y[0] * y[2 * k] + A_Y[1] * y[2 * k + 1])
            + (A_U[0] * u[2 * k] + A_U[1] * u[2 * k + 1])
            - C_UPPER;
    }
    match state.behaviour {
        Behaviour::NanValue => g[2] = f64::NAN,
        Behaviour::Fail => {
            let message = CString::new("the limit table is missing").unwrap();
            unsafe { diffmpc::ffi::user_plant::dmpc_callback_error(message.as_ptr()) };
            return 3;
        }
        Behaviour::Reenter => {
            let mut plan = [0.0; 2 * HORIZON];
            state.inner_status =
                Some(unsafe { dmpc_mpc_plan(state.mpc, plan.as_mut_ptr(), plan.len()) });
        }
        _ => {}
    }
    0
}

unsafe extern "C" fn c_vjp(
    _y: *const f64,
    ny: usize,
    _u: *const f64,
    nu: usize,
    horizon: usize,
    lambda: *const f64,
    m: usize,
    y_bar: *mut f64,
    u_bar: *mut f64,
    user_data: *mut c_void,
) -> c_int {
    let state = unsafe { &*(user_data as *const CState) };
    let lambda = unsafe { std::slice::from_raw_parts(lambda, m) };
    let y_bar = unsafe { std::slice::from_raw_parts_mut(y_bar, ny) };
    let u_bar = unsafe { std::slice::from_raw_parts_mut(u_bar, nu) };
    for k in 0..horizon {
        for j in 0..2 {
            y_bar[2 * k + j] = lambda[k] * A_Y[j];
            u_bar[2 * k + j] = lambda[k] * A_U[j];
        }
    }
    if state.behaviour == Behaviour::NanVjp {
        u_bar[1] = f64::INFINITY;
    }
    0
}

fn c_plant() -> *mut DmpcPlant {
    let config = CString::new(LINEAR).unwrap();
    let mut p = null_mut();
    assert_eq!(
        unsafe { dmpc_plant_create(config.as_ptr(), &mut p) },
        DMPC_OK
    );
    p
}

fn c_mpc(p: *const DmpcPlant, objective: &CString) -> *mut DmpcMpc {
    let mut o = std::mem::MaybeUninit::<DmpcMpcOptions>::uninit();
    assert_eq!(unsafe { dmpc_mpc_options_default(o.as_mut_ptr()) }, DMPC_OK);
    let mut o = unsafe { o.assume_init() };
    o.horizon = HORIZON;
    o.solver = DmpcMpcSolver::DMPC_MPC_PROJECTED_QUASI_NEWTON as u32;
    o.max_iterations = 200;
    o.learning_rate = 0.1;
    o.tolerance = 1e-12;
    o.constraint_tolerance = 1e-10;
    o.max_outer_iterations = 40;
    let mut m = null_mut();
    let status = unsafe { dmpc_mpc_create(p, &o, objective.as_ptr(), &mut m) };
    assert_eq!(status, DMPC_OK, "{}", last_error());
    m
}

fn new_info(size: usize) -> DmpcSolveInfo {
    DmpcSolveInfo {
        struct_size: size,
        status: DmpcSolveStatus::DMPC_SOLVE_STALLED,
        iterations: 0,
        loss_evaluations: 0,
        gradient_evaluations: 0,
        final_loss: 0.0,
        optimality: 0.0,
        solve_time_s: 0.0,
        max_constraint_violation: -1.0,
    }
}

fn c_solve(m: *mut DmpcMpc, info: &mut DmpcSolveInfo) -> (DmpcStatus, [f64; 2]) {
    let (x0, u_prev) = ([1.0, -0.5], [0.0, 0.0]);
    let mut u = [f64::NAN; 2];
    let status = unsafe {
        dmpc_mpc_solve(
            m,
            x0.as_ptr(),
            2,
            std::ptr::null(),
            0,
            u_prev.as_ptr(),
            2,
            u.as_mut_ptr(),
            2,
            info,
        )
    };
    (status, u)
}

fn add(m: *mut DmpcMpc, state: &mut CState, count: usize) -> DmpcStatus {
    unsafe {
        dmpc_mpc_add_constraint(
            m,
            Some(c_value),
            Some(c_vjp),
            count,
            state as *mut CState as *mut c_void,
        )
    }
}

fn plan_of(m: *mut DmpcMpc) -> Vec<f64> {
    let mut plan = vec![0.0; 2 * HORIZON];
    assert_eq!(
        unsafe { dmpc_mpc_plan(m, plan.as_mut_ptr(), plan.len()) },
        DMPC_OK
    );
    plan
}

#[test]
fn a_c_constraint_callback_gives_the_result_of_its_json_twin() {
    let p = c_plant();
    let json = c_objective(&format!(
        r#"{{"a_y":[{}],"a_u":[{}],"upper":{C_UPPER:e}}}"#,
        list(&A_Y),
        list(&A_U)
    ));
    let twin = c_mpc(p, &json);
    let with_callback = c_mpc(p, &c_objective(""));
    let mut state = CState {
        behaviour: Behaviour::Honest,
        mpc: with_callback,
        inner_status: None,
    };
    assert_eq!(
        add(with_callback, &mut state, HORIZON),
        DMPC_OK,
        "{}",
        last_error()
    );
    let unconstrained = c_mpc(p, &c_objective(""));
    let (mut a, mut b, mut c) = (
        new_info(std::mem::size_of::<DmpcSolveInfo>()),
        new_info(std::mem::size_of::<DmpcSolveInfo>()),
        new_info(std::mem::size_of::<DmpcSolveInfo>()),
    );
    let (sa, ua) = c_solve(twin, &mut a);
    let (sb, ub) = c_solve(with_callback, &mut b);
    let (sc, _) = c_solve(unconstrained, &mut c);
    assert_eq!(
        (sa, sb, sc),
        (DMPC_OK, DMPC_OK, DMPC_OK),
        "{}",
        last_error()
    );
    // Without the constraint it is violated: the limit binds.
    assert_eq!(c.max_constraint_violation, 0.0);
    let free_plan = plan_of(unconstrained);
    let mut state_probe = [0.0; HORIZON];
    let y_free = rollout_outputs(p, &free_plan);
    for k in 0..HORIZON {
        state_probe[k] = A_Y[0] * y_free[2 * k]
            + A_Y[1] * y_free[2 * k + 1]
            + A_U[0] * free_plan[2 * k]
            + A_U[1] * free_plan[2 * k + 1]
            - C_UPPER;
    }
    assert!(state_probe.iter().any(|g| *g > 1e-3), "{state_probe:?}");
    for info in [&a, &b] {
        assert_eq!(
            info.status,
            DmpcSolveStatus::DMPC_SOLVE_CONVERGED,
            "{info:?}"
        );
        assert!(
            (0.0..=1e-9).contains(&info.max_constraint_violation),
            "{info:?}"
        );
    }
    assert_eq!(ua, ub, "u_apply: JSON vs callback");
    assert_eq!(plan_of(twin), plan_of(with_callback));
    assert_eq!(a.iterations, b.iterations);
    for m in [twin, with_callback, unconstrained] {
        unsafe { dmpc_mpc_free(m) };
    }
    unsafe { dmpc_plant_free(p) };
}

fn rollout_outputs(p: *const DmpcPlant, plan: &[f64]) -> Vec<f64> {
    let (x0, mut y) = ([1.0, -0.5], vec![0.0; plan.len()]);
    let status = unsafe {
        dmpc_rollout(
            p,
            x0.as_ptr(),
            2,
            plan.as_ptr(),
            plan.len(),
            std::ptr::null(),
            0,
            y.as_mut_ptr(),
            y.len(),
            null_mut(),
            0,
        )
    };
    assert_eq!(status, DMPC_OK, "{}", last_error());
    y
}

/// Runs `body` on its own thread and fails if it does not finish within `seconds`.
fn within<T: Send + 'static>(seconds: u64, body: impl FnOnce() -> T + Send + 'static) -> T {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(body());
    });
    rx.recv_timeout(Duration::from_secs(seconds))
        .unwrap_or_else(|_| panic!("no answer within {seconds} s: the call hangs (deadlock?)"))
}

fn hostile_solve(behaviour: Behaviour) -> (DmpcStatus, String, Option<DmpcStatus>, f64) {
    let p = c_plant();
    let m = c_mpc(p, &c_objective(""));
    let mut state = CState {
        behaviour,
        mpc: m,
        inner_status: None,
    };
    assert_eq!(add(m, &mut state, HORIZON), DMPC_OK);
    let mut info = new_info(std::mem::size_of::<DmpcSolveInfo>());
    let (status, u) = c_solve(m, &mut info);
    let message = last_error();
    unsafe {
        dmpc_mpc_free(m);
        dmpc_plant_free(p);
    }
    (status, message, state.inner_status, u[0])
}

#[test]
fn hostile_constraint_callbacks_give_a_status_and_a_message() {
    within(60, || {
        let (status, message, _, u) = hostile_solve(Behaviour::NanValue);
        assert_eq!(status, DMPC_ERROR_NON_FINITE, "{message}");
        assert!(
            message.contains("constraint callback 0: g[2] is NaN"),
            "{message}"
        );
        assert!(u.is_nan(), "no output is written on failure");
        let (status, message, _, _) = hostile_solve(Behaviour::NanVjp);
        assert_eq!(status, DMPC_ERROR_NON_FINITE, "{message}");
        assert!(
            message.contains("constraint callback 0 VJP: u_bar[1] is inf"),
            "{message}"
        );
        let (status, message, _, _) = hostile_solve(Behaviour::Fail);
        assert_eq!(status, DMPC_ERROR_CALLBACK, "{message}");
        assert!(
            message.contains("value callback returned 3: the limit table is missing"),
            "{message}"
        );
        // A callback calling back into the controller that runs it: refused, not deadlocked.
        let (status, message, inner, _) = hostile_solve(Behaviour::Reenter);
        assert_eq!(status, DMPC_OK, "{message}");
        assert_eq!(inner, Some(DMPC_ERROR_INVALID_ARGUMENT));
    });
}

#[test]
fn add_constraint_refuses_null_callbacks_and_a_wrong_count() {
    let p = c_plant();
    let m = c_mpc(p, &c_objective(""));
    let mut state = CState {
        behaviour: Behaviour::Honest,
        mpc: m,
        inner_status: None,
    };
    let data = &mut state as *mut CState as *mut c_void;
    let status = unsafe { dmpc_mpc_add_constraint(m, None, Some(c_vjp), 5, data) };
    assert_eq!(status, DMPC_ERROR_NULL_POINTER);
    assert!(last_error().contains("value is NULL"), "{}", last_error());
    let status = unsafe { dmpc_mpc_add_constraint(m, Some(c_value), None, 5, data) };
    assert_eq!(status, DMPC_ERROR_NULL_POINTER);
    for bad in [0, usize::MAX] {
        assert_eq!(add(m, &mut state, bad), DMPC_ERROR_INVALID_ARGUMENT);
        assert!(last_error().contains("1 ≤ m ≤"), "{}", last_error());
    }
    let status =
        unsafe { dmpc_mpc_add_constraint(null_mut(), Some(c_value), Some(c_vjp), 5, data) };
    assert_eq!(status, DMPC_ERROR_NULL_POINTER);
    // Nothing was added: an unconstrained solve reports no violation.
    let mut info = new_info(std::mem::size_of::<DmpcSolveInfo>());
    assert_eq!(c_solve(m, &mut info).0, DMPC_OK);
    assert_eq!(info.max_constraint_violation, 0.0);
    unsafe {
        dmpc_mpc_free(m);
        dmpc_plant_free(p);
    }
}

#[test]
fn a_v1_solve_info_gets_every_field_but_the_violation() {
    let p = c_plant();
    let m = c_mpc(
        p,
        &c_objective(&format!(
            r#"{{"a_y":[{}],"a_u":[{}],"upper":{C_UPPER:e}}}"#,
            list(&A_Y),
            list(&A_U)
        )),
    );
    let v1 = std::mem::offset_of!(DmpcSolveInfo, max_constraint_violation);
    let mut info = new_info(v1);
    info.max_constraint_violation = 12345.0; // stands for the memory after a v1 struct
    assert_eq!(c_solve(m, &mut info).0, DMPC_OK, "{}", last_error());
    assert_eq!(info.struct_size, v1);
    assert_eq!(info.status, DmpcSolveStatus::DMPC_SOLVE_CONVERGED);
    assert!(info.iterations > 0 && info.loss_evaluations > 0);
    assert_eq!(
        info.max_constraint_violation, 12345.0,
        "written past a v1 struct"
    );
    for bad in [v1 - 8, v1 + 4, std::mem::size_of::<DmpcSolveInfo>() + 8] {
        let mut info = new_info(bad);
        assert_eq!(c_solve(m, &mut info).0, DMPC_ERROR_INVALID_ARGUMENT);
        assert!(
            last_error().contains("info.struct_size"),
            "{}",
            last_error()
        );
    }
    unsafe {
        dmpc_mpc_free(m);
        dmpc_plant_free(p);
    }
}

#[test]
fn c_set_linear_constraint_bounds_equals_the_json_and_refuses_nan() {
    let p = c_plant();
    let moved = c_mpc(p, &c_objective(r#"{"a_u":[1,1],"upper":5}"#));
    let built = c_mpc(p, &c_objective(r#"{"a_u":[1,1],"upper":0.4,"lower":-0.3}"#));
    let set =
        |m, i, lower, upper| unsafe { dmpc_mpc_set_linear_constraint_bounds(m, i, lower, upper) };
    assert_eq!(set(moved, 0, -0.3, 0.4), DMPC_OK);
    let (mut a, mut b) = (
        new_info(size_of::<DmpcSolveInfo>()),
        new_info(size_of::<DmpcSolveInfo>()),
    );
    assert_eq!(c_solve(moved, &mut a).0, DMPC_OK);
    assert_eq!(c_solve(built, &mut b).0, DMPC_OK);
    assert_eq!(plan_of(moved), plan_of(built));
    assert!(plan_of(moved)
        .chunks(2)
        .any(|u| (u[0] + u[1] - 0.4).abs() < 1e-12));
    assert!(
        a.max_constraint_violation <= 1e-12,
        "{}",
        a.max_constraint_violation
    );
    for (status, lower, upper, needle) in [
        (DMPC_ERROR_NON_FINITE, f64::NAN, 1.0, "NaN"),
        (DMPC_ERROR_INVALID_ARGUMENT, 1.0, 0.0, "above upper"),
        (
            DMPC_ERROR_INVALID_ARGUMENT,
            f64::INFINITY,
            f64::INFINITY,
            "no value",
        ),
    ] {
        assert_eq!(set(moved, 0, lower, upper), status);
        let message = last_error();
        assert!(
            message.contains("dmpc_mpc_set_linear_constraint_bounds") && message.contains(needle),
            "{message}"
        );
    }
    assert_eq!(set(moved, 1, 0.0, 1.0), DMPC_ERROR_INVALID_ARGUMENT);
    assert!(last_error().contains("does not exist"), "{}", last_error());
    assert_eq!(set(null_mut(), 0, 0.0, 1.0), DMPC_ERROR_NULL_POINTER);
    // Nothing changed: the next (warm-started) solves agree again.
    assert_eq!(c_solve(moved, &mut a).0, DMPC_OK);
    assert_eq!(c_solve(built, &mut b).0, DMPC_OK);
    assert_eq!(plan_of(moved), plan_of(built));
    unsafe {
        dmpc_mpc_free(moved);
        dmpc_mpc_free(built);
        dmpc_plant_free(p);
    }
}
