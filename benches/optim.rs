//! The dense linear algebra of the solvers at the sizes the library meets: the 35-variable QP of
//! an IPF quasi-Newton step (N = 5 stages × 7 quadrupoles, box and rate limits), and one
//! Levenberg–Marquardt update (normal equations and damped Cholesky solve) for the IPF estimator's
//! window (10 records × 8 sizes, 4 parameters) and for a state-sized problem (400 × 60), on faer
//! as the library does it and, beside it, the same update on nalgebra (the implementation faer
//! replaced), so the change stays measured; the QP likewise beside the implementation it replaced
//! (tests/suite/support/qp_reference.rs).

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use diffmpc::optim::levenberg_marquardt::{damped_step, normal_equations};
use diffmpc::optim::qp::{solve_qp, Constraint};
use faer::Mat;
use nalgebra::{DMatrix, DVector};

#[path = "../tests/suite/support/qp_reference.rs"]
mod qp_reference;

/// A deterministic SPD inverse Hessian like the BFGS model of an IPF solve (dense, graded).
fn inverse_hessian(n: usize) -> DMatrix<f64> {
    let w = DMatrix::from_fn(n, n, |i, j| {
        ((i * 7 + j * 3) as f64 * 0.37).sin() / n as f64
    });
    let mut h = &w * w.transpose();
    for i in 0..n {
        h[(i, i)] += 0.05 * (1.0 + (i % 7) as f64);
    }
    h
}

/// Box and rate limits on the step d of a 5 × 7 plan, about a third of them binding.
fn ipf_qp() -> (DMatrix<f64>, Vec<f64>, Vec<Constraint>) {
    let (stages, inputs) = (5, 7);
    let n = stages * inputs;
    let mut constraints = Vec::new();
    for k in 0..stages {
        for j in 0..inputs {
            let i = k * inputs + j;
            constraints.push(Constraint::single(i, 1.0, -0.8));
            constraints.push(Constraint::single(i, -1.0, -0.8));
            if k > 0 {
                constraints.push(Constraint::pair(i, 1.0, i - inputs, -1.0, -0.3));
                constraints.push(Constraint::pair(i, -1.0, i - inputs, 1.0, -0.3));
            }
        }
    }
    let g = (0..n).map(|i| 40.0 * ((i as f64) * 1.3).sin()).collect();
    (inverse_hessian(n), g, constraints)
}

fn jacobian_entry(i: usize, j: usize, cols: usize) -> f64 {
    ((i * 13 + j * 5) as f64 * 0.21).sin() + if i % cols == j { 2.0 } else { 0.0 }
}

fn residuals(rows: usize) -> Vec<f64> {
    (0..rows).map(|i| (i as f64 * 0.7).cos()).collect()
}

/// The update as it was written on nalgebra before the move to faer.
fn nalgebra_update(jac: &DMatrix<f64>, r: &[f64], mu: f64) -> DVector<f64> {
    let jtj = jac.transpose() * jac;
    let jtr = jac.transpose() * DVector::from_column_slice(r);
    let largest = jtj.diagonal().amax();
    let mut a = jtj.clone();
    for i in 0..jtj.nrows() {
        a[(i, i)] += mu * (jtj[(i, i)] + 1e-12 * (1.0 + largest));
    }
    a.cholesky().unwrap().solve(&(-jtr))
}

fn bench_qp(c: &mut Criterion) {
    let (h_nalgebra, g, constraints) = ipf_qp();
    let h = Mat::from_fn(35, 35, |i, j| h_nalgebra[(i, j)]);
    let mut active = 0;
    c.bench_function("qp ipf 35 variables", |b| {
        b.iter(|| {
            let mut p = vec![0.0; 35];
            let mut working = Vec::new();
            solve_qp(&h, black_box(&g), &constraints, &mut p, &mut working).unwrap();
            active = working.len();
        })
    });
    eprintln!("qp ipf: {active} constraints active at the solution");
    c.bench_function(
        "qp ipf 35 variables (before: nalgebra, basis rebuilt per candidate)",
        |b| {
            b.iter(|| {
                let mut p = vec![0.0; 35];
                let mut working = Vec::new();
                qp_reference::reference_solve_qp(
                    &h_nalgebra,
                    black_box(&g),
                    &constraints,
                    &mut p,
                    &mut working,
                )
                .unwrap();
            })
        },
    );
}

fn bench_lm(c: &mut Criterion) {
    for (rows, cols) in [(80usize, 4usize), (400, 60)] {
        let r = residuals(rows);
        let jac = Mat::from_fn(rows, cols, |i, j| jacobian_entry(i, j, cols));
        c.bench_function(&format!("lm update {rows}x{cols}"), |b| {
            b.iter(|| {
                let (jtj, jtr) = normal_equations(black_box(&jac), &r);
                damped_step(&jtj, &jtr, 1e-3).unwrap()
            })
        });
        let jac = DMatrix::from_fn(rows, cols, |i, j| jacobian_entry(i, j, cols));
        c.bench_function(&format!("lm update {rows}x{cols} (nalgebra)"), |b| {
            b.iter(|| nalgebra_update(black_box(&jac), &r, 1e-3))
        });
    }
}

criterion_group!(benches, bench_qp, bench_lm);
criterion_main!(benches);
