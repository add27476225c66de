//! The active-set QP as it was before the rewrite for speed (commit 6a7bbea, `src/optim/qp.rs`),
//! kept verbatim but for its name, error type and the row accessor (`c.terms()`, which
//! also serves general rows): the oracle the new solver is compared against
//! to round-off (tests/suite/optim_solvers.rs), and the "before" number beside it in benches/optim.rs.
//! It rebuilds a Gram–Schmidt basis of the working set's normals for every blocking candidate,
//! O(m·n·|W|²) per iteration.

#![allow(dead_code)]

use diffmpc::optim::qp::Constraint;
use nalgebra::{DMatrix, DVector};

/// Solves the QP from the feasible point `p` (overwritten with the solution), given H = G⁻¹ (the
/// inverse Hessian, which quasi-Newton methods maintain directly). `working` is a warm start for
/// the active set (indices of constraints believed active; filtered to those active at `p`) and
/// returns the final active set. Returns the number of active-set iterations. Fails if `p` is
/// infeasible or the iteration limit is hit.
pub fn reference_solve_qp(
    h: &DMatrix<f64>,
    g: &[f64],
    constraints: &[Constraint],
    p: &mut [f64],
    working: &mut Vec<usize>,
) -> Result<usize, String> {
    let n = p.len();
    let scale = 1.0 + p.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let feasibility_tol = 1e-12 * scale;
    if let Some(i) = constraints.iter().position(|c| c.slack(p) < -1e-9 * scale) {
        return Err(format!(
            "qp: start point violates constraint {i} by {}",
            -constraints[i].slack(p)
        ));
    }
    let is_active = |i: usize, p: &[f64]| constraints[i].slack(p).abs() <= feasibility_tol;
    let warm: Vec<usize> = working
        .iter()
        .copied()
        .filter(|&i| is_active(i, p))
        .collect();
    let mut candidates = warm.clone();
    candidates.extend((0..constraints.len()).filter(|i| !warm.contains(i) && is_active(*i, p)));
    // Keep only independent normals so the reduced system stays regular (e.g. a box and a rate
    // bound on the same entry have the same normal).
    *working = independent_subset(constraints, &candidates, n);
    let g = DVector::from_column_slice(g);
    // The model gradient G p + g (G = H⁻¹ is never formed beyond this one solve), then kept up to
    // date from the EQP's own relation G·step = Aᵀλ − grad.
    let mut grad = if p.iter().all(|v| *v == 0.0) {
        g.clone()
    } else {
        let factor = h
            .clone()
            .cholesky()
            .ok_or_else(|| "qp: the inverse Hessian is not positive definite".to_string())?;
        factor.solve(&DVector::from_column_slice(p)) + &g
    };

    let max_iterations = 10 * (n + constraints.len()) + 100;
    // After a full, unblocked step p minimises the model on the working set; the next step is zero
    // up to round-off, so it is not trusted to be exactly zero.
    let mut at_working_set_minimum = false;
    for iteration in 0..max_iterations {
        let (step, multipliers) = equality_qp(h, &grad, constraints, working)?;
        let step_norm = step.amax();
        if at_working_set_minimum || step_norm <= 1e-14 * scale {
            at_working_set_minimum = false;
            // Stationary on the working set: optimal if every multiplier is non-negative;
            // otherwise release the lowest-index negative one (Bland's rule, against cycling).
            let tol = 1e-12 * (1.0 + grad.amax());
            match multipliers.iter().position(|&l| l < -tol) {
                None => return Ok(iteration),
                Some(w) => {
                    working.remove(w);
                }
            }
            continue;
        }
        // Longest feasible step along `step`, up to 1.
        let mut alpha = 1.0;
        let mut blocking = None;
        for (i, c) in constraints.iter().enumerate() {
            if working.contains(&i) {
                continue;
            }
            let a_step = c.dot(step.as_slice());
            if a_step < 0.0 {
                let slack = c.slack(p);
                let limit = slack.max(0.0) / -a_step;
                // An active constraint in the span of the working set has a·step = 0 but for
                // round-off; it cannot block (adding it would be pruned again: a cycle).
                let parallel_to_working_set = -a_step <= 1e-8 * step_norm;
                if slack <= feasibility_tol
                    && parallel_to_working_set
                    && depends_on(constraints, working, i, n)
                {
                    continue;
                }
                if limit < alpha {
                    alpha = limit;
                    blocking = Some(i);
                }
            }
        }
        for (pi, si) in p.iter_mut().zip(step.iter()) {
            *pi += alpha * si;
        }
        // G step = −grad + Aᵀλ  ⇒  grad(p + α step) = grad + α (Aᵀλ − grad).
        let a_lambda = constraint_combination(constraints, working, &multipliers, n);
        let change = (a_lambda - &grad) * alpha;
        grad += change;
        match blocking {
            Some(i) => {
                working.push(i);
                *working = independent_subset(constraints, working, n);
            }
            None => at_working_set_minimum = true,
        }
    }
    Err(format!(
        "qp: no convergence in {max_iterations} active-set iterations"
    ))
}

/// Σ_w λ_w a_w as a dense vector.
fn constraint_combination(
    constraints: &[Constraint],
    working: &[usize],
    lambda: &[f64],
    n: usize,
) -> DVector<f64> {
    let mut out = DVector::zeros(n);
    for (&ci, &l) in working.iter().zip(lambda) {
        let c = &constraints[ci];
        for &(i, a) in c.terms() {
            out[i] += l * a;
        }
    }
    out
}

/// min ½ sᵀGs + gradᵀs s.t. a_iᵀ s = 0 (i in working), with H = G⁻¹, by the range-space
/// method: (A H Aᵀ) λ = A H grad, s = H (Aᵀλ − grad). A has one or two non-zeros per row, so
/// H Aᵀ costs O(n) per constraint and the reduced system is |W| × |W|.
fn equality_qp(
    h: &DMatrix<f64>,
    grad: &DVector<f64>,
    constraints: &[Constraint],
    working: &[usize],
) -> Result<(DVector<f64>, Vec<f64>), String> {
    let n = grad.len();
    let m = working.len();
    let mut ha = DMatrix::<f64>::zeros(n, m);
    for (w, &ci) in working.iter().enumerate() {
        let c = &constraints[ci];
        for &(i, a) in c.terms() {
            ha.column_mut(w).axpy(a, &h.column(i), 1.0);
        }
    }
    let h_grad = h * grad;
    if m == 0 {
        return Ok((-h_grad, Vec::new()));
    }
    let mut reduced = DMatrix::<f64>::zeros(m, m);
    let mut rhs = DVector::<f64>::zeros(m);
    for (w, &ci) in working.iter().enumerate() {
        let c = &constraints[ci];
        for &(i, a) in c.terms() {
            for v in 0..m {
                reduced[(w, v)] += a * ha[(i, v)];
            }
            rhs[w] += a * h_grad[i];
        }
    }
    let factor = reduced
        .cholesky()
        .ok_or_else(|| "qp: singular reduced KKT system".to_string())?;
    let mut lambda = factor.solve(&rhs);
    let mut step = &ha * &lambda - h_grad;
    // Iterative refinement: an ill-conditioned H (a quasi-Newton model under a growing penalty)
    // leaves A·step visibly non-zero, and a step that leaves its own working set lets dependent
    // constraints block it and the method cycle. Two corrections restore A·step = 0 to round-off.
    for _ in 0..2 {
        let residual = DVector::from_iterator(
            m,
            working
                .iter()
                .map(|&ci| constraints[ci].dot(step.as_slice())),
        );
        if residual.amax() <= 1e-15 * step.amax() {
            break;
        }
        let correction = factor.solve(&residual);
        step -= &ha * &correction;
        lambda -= correction;
    }
    Ok((step, lambda.iter().copied().collect()))
}

/// Whether constraint i's normal lies in the span of the working set's normals.
fn depends_on(constraints: &[Constraint], working: &[usize], i: usize, n: usize) -> bool {
    let mut with = working.to_vec();
    with.push(i);
    independent_subset(constraints, &with, n).len() == working.len()
}

/// A linearly independent subset of the given constraints' normals (Gram–Schmidt on the dense
/// normals; n is small).
fn independent_subset(constraints: &[Constraint], candidates: &[usize], n: usize) -> Vec<usize> {
    let mut basis: Vec<Vec<f64>> = Vec::new();
    let mut kept = Vec::new();
    for &ci in candidates {
        let c = &constraints[ci];
        let mut v = vec![0.0; n];
        for &(i, a) in c.terms() {
            v[i] += a;
        }
        let original: f64 = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        for b in &basis {
            let proj: f64 = v.iter().zip(b).map(|(x, y)| x * y).sum();
            for (x, y) in v.iter_mut().zip(b) {
                *x -= proj * y;
            }
        }
        let rest: f64 = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        if rest > 1e-10 * original {
            basis.push(v.iter().map(|x| x / rest).collect());
            kept.push(ci);
        }
    }
    kept
}
