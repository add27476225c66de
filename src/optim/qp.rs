//! A dense convex QP solver for the small problems of MPC plans (tens to a few hundred variables):
//!
//!     minimise ½ pᵀ G p + gᵀ p   subject to  a_iᵀ p ≥ b_i,
//!
//! G symmetric positive definite and given through its inverse H, by the primal active-set method
//! (Nocedal & Wright, Alg. 16.3) from a feasible start, each equality subproblem solved in range
//! space (only a |W| × |W| system per iteration). Each constraint touches at most two variables (box and rate limits), so
//! they are stored sparsely. The answer is exact up to the round-off of the KKT solves, which makes
//! it both the exact Euclidean projection (G = I) and the quasi-Newton subproblem solver.

use faer::linalg::solvers::Solve;
use faer::{Col, ColRef, Mat, Side};

use crate::error::{Error, Result};

/// aᵀp ≥ b with a having one or two non-zeros.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Constraint {
    pub terms: [(usize, f64); 2],
    pub count: usize,
    pub rhs: f64,
}

impl Constraint {
    pub fn single(i: usize, a: f64, rhs: f64) -> Self {
        Constraint {
            terms: [(i, a), (0, 0.0)],
            count: 1,
            rhs,
        }
    }

    pub fn pair(i: usize, a: f64, j: usize, b: f64, rhs: f64) -> Self {
        Constraint {
            terms: [(i, a), (j, b)],
            count: 2,
            rhs,
        }
    }

    pub fn dot(&self, p: &[f64]) -> f64 {
        self.terms[..self.count]
            .iter()
            .map(|&(i, a)| a * p[i])
            .sum()
    }

    /// How far the constraint is satisfied (≥ 0 when feasible).
    pub fn slack(&self, p: &[f64]) -> f64 {
        self.dot(p) - self.rhs
    }
}

/// Solves the QP from the feasible point `p` (overwritten with the solution), given H = G⁻¹ (the
/// inverse Hessian, which quasi-Newton methods maintain directly). `working` is a warm start for
/// the active set (indices of constraints believed active; filtered to those active at `p`) and
/// returns the final active set. Returns the number of active-set iterations. Fails if `p` is
/// infeasible or the iteration limit is hit.
pub fn solve_qp(
    h: &Mat<f64>,
    g: &[f64],
    constraints: &[Constraint],
    p: &mut [f64],
    working: &mut Vec<usize>,
) -> Result<usize> {
    let n = p.len();
    let scale = 1.0 + p.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let feasibility_tol = 1e-12 * scale;
    if let Some(i) = constraints.iter().position(|c| c.slack(p) < -1e-9 * scale) {
        return Err(Error::Numerical(format!(
            "qp: start point violates constraint {i} by {}",
            -constraints[i].slack(p)
        )));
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
    let mut basis = NormalBasis::new(n);
    working.clear();
    for &ci in &candidates {
        if basis.try_push(&constraints[ci]) {
            working.push(ci);
        }
    }
    let mut in_working = vec![false; constraints.len()];
    for &ci in working.iter() {
        in_working[ci] = true;
    }
    let g = ColRef::from_slice(g);
    // The model gradient G p + g (G = H⁻¹ is never formed beyond this one solve), then kept up to
    // date from the EQP's own relation G·step = Aᵀλ − grad.
    let mut grad: Col<f64> = if p.iter().all(|v| *v == 0.0) {
        g.to_owned()
    } else {
        let factor = h.llt(Side::Lower).map_err(|_| {
            Error::Numerical("qp: the inverse Hessian is not positive definite".into())
        })?;
        factor.solve(ColRef::from_slice(p)) + g
    };

    let max_iterations = 10 * (n + constraints.len()) + 100;
    // After a full, unblocked step p minimises the model on the working set; the next step is zero
    // up to round-off, so it is not trusted to be exactly zero.
    let mut at_working_set_minimum = false;
    for iteration in 0..max_iterations {
        let (step, multipliers) = equality_qp(h, &grad, constraints, working)?;
        let step_norm = amax(step.as_ref());
        if at_working_set_minimum || step_norm <= 1e-14 * scale {
            at_working_set_minimum = false;
            // Stationary on the working set: optimal if every multiplier is non-negative;
            // otherwise release the lowest-index negative one (Bland's rule, against cycling).
            let tol = 1e-12 * (1.0 + amax(grad.as_ref()));
            match multipliers.iter().position(|&l| l < -tol) {
                None => return Ok(iteration),
                Some(w) => {
                    in_working[working.remove(w)] = false;
                    basis.truncate(w);
                    for &ci in &working[w..] {
                        // Normals after w keep their order; their basis vectors are rebuilt and
                        // stay independent (a subset of an independent set).
                        let kept = basis.try_push(&constraints[ci]);
                        debug_assert!(kept);
                    }
                }
            }
            continue;
        }
        // Longest feasible step along `step`, up to 1.
        let mut alpha = 1.0;
        let mut blocking = None;
        for (i, c) in constraints.iter().enumerate() {
            if in_working[i] {
                continue;
            }
            let a_step = c.dot(as_slice(step.as_ref()));
            if a_step < 0.0 {
                let slack = c.slack(p);
                let limit = slack.max(0.0) / -a_step;
                // An active constraint in the span of the working set has a·step = 0 but for
                // round-off; it cannot block (adding it would be pruned again: a cycle).
                let parallel_to_working_set = -a_step <= 1e-8 * step_norm;
                if slack <= feasibility_tol && parallel_to_working_set && !basis.is_independent(c) {
                    continue;
                }
                if limit < alpha {
                    alpha = limit;
                    blocking = Some(i);
                }
            }
        }
        for (pi, si) in p.iter_mut().zip(as_slice(step.as_ref())) {
            *pi += alpha * si;
        }
        // G step = −grad + Aᵀλ  ⇒  grad(p + α step) = grad + α (Aᵀλ − grad).
        let a_lambda = constraint_combination(constraints, working, &multipliers, n);
        grad = &grad + (a_lambda - &grad) * alpha;
        match blocking {
            Some(i) => {
                if basis.try_push(&constraints[i]) {
                    working.push(i);
                    in_working[i] = true;
                }
            }
            None => at_working_set_minimum = true,
        }
    }
    Err(Error::Numerical(format!(
        "qp: no convergence in {max_iterations} active-set iterations"
    )))
}

/// The contiguous storage of an owned column.
fn as_slice(c: ColRef<'_, f64>) -> &[f64] {
    c.try_as_col_major()
        .expect("owned faer columns are contiguous")
        .as_slice()
}

fn amax(c: ColRef<'_, f64>) -> f64 {
    c.iter().fold(0.0f64, |m, v| m.max(v.abs()))
}

/// Σ_w λ_w a_w as a dense vector.
fn constraint_combination(
    constraints: &[Constraint],
    working: &[usize],
    lambda: &[f64],
    n: usize,
) -> Col<f64> {
    let mut out = Col::zeros(n);
    for (&ci, &l) in working.iter().zip(lambda) {
        let c = &constraints[ci];
        for &(i, a) in &c.terms[..c.count] {
            out[i] += l * a;
        }
    }
    out
}

/// min ½ sᵀGs + gradᵀs s.t. a_iᵀ s = 0 (i in working), with H = G⁻¹, by the range-space
/// method: (A H Aᵀ) λ = A H grad, s = H (Aᵀλ − grad). A has one or two non-zeros per row, so
/// H Aᵀ costs O(n) per constraint and the reduced system is |W| × |W|.
fn equality_qp(
    h: &Mat<f64>,
    grad: &Col<f64>,
    constraints: &[Constraint],
    working: &[usize],
) -> Result<(Col<f64>, Vec<f64>)> {
    let n = grad.nrows();
    let m = working.len();
    let mut ha = Mat::<f64>::zeros(n, m);
    for (w, &ci) in working.iter().enumerate() {
        let c = &constraints[ci];
        for &(i, a) in &c.terms[..c.count] {
            let column = h.col(i);
            for (out, v) in ha.col_mut(w).iter_mut().zip(column.iter()) {
                *out += a * v;
            }
        }
    }
    let h_grad = h * grad;
    if m == 0 {
        return Ok((-h_grad, Vec::new()));
    }
    let mut reduced = Mat::<f64>::zeros(m, m);
    let mut rhs = Col::<f64>::zeros(m);
    for (w, &ci) in working.iter().enumerate() {
        let c = &constraints[ci];
        for &(i, a) in &c.terms[..c.count] {
            for v in 0..m {
                reduced[(w, v)] += a * ha[(i, v)];
            }
            rhs[w] += a * h_grad[i];
        }
    }
    let factor = reduced
        .llt(Side::Lower)
        .map_err(|_| Error::Numerical("qp: singular reduced KKT system".into()))?;
    let mut lambda = factor.solve(&rhs);
    let mut step = &ha * &lambda - h_grad;
    // Iterative refinement: an ill-conditioned H (a quasi-Newton model under a growing penalty)
    // leaves A·step visibly non-zero, and a step that leaves its own working set lets dependent
    // constraints block it and the method cycle. Two corrections restore A·step = 0 to round-off.
    for _ in 0..2 {
        let residual = Col::from_fn(m, |w| constraints[working[w]].dot(as_slice(step.as_ref())));
        if amax(residual.as_ref()) <= 1e-15 * amax(step.as_ref()) {
            break;
        }
        let correction = factor.solve(&residual);
        step -= &ha * &correction;
        lambda -= correction;
    }
    Ok((step, lambda.iter().copied().collect()))
}

/// An orthonormal basis of the working set's normals, by Gram–Schmidt in working-set order, kept
/// up to date as constraints enter and leave (one O(|W|·n) projection per test), so the
/// independence test of a blocking candidate no longer rebuilds the basis of the whole working set.
struct NormalBasis {
    n: usize,
    /// |W| vectors of length n, row after row.
    vectors: Vec<f64>,
    residual: Vec<f64>,
}

impl NormalBasis {
    fn new(n: usize) -> Self {
        NormalBasis {
            n,
            vectors: Vec::new(),
            residual: vec![0.0; n],
        }
    }

    /// Projects the constraint's normal off the basis into `residual`; returns (‖rest‖, ‖a‖).
    fn project(&mut self, c: &Constraint) -> (f64, f64) {
        let v = &mut self.residual;
        v.iter_mut().for_each(|x| *x = 0.0);
        for &(i, a) in &c.terms[..c.count] {
            v[i] += a;
        }
        let original: f64 = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        for b in self.vectors.chunks_exact(self.n) {
            let proj: f64 = v.iter().zip(b).map(|(x, y)| x * y).sum();
            for (x, y) in v.iter_mut().zip(b) {
                *x -= proj * y;
            }
        }
        let rest: f64 = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        (rest, original)
    }

    /// Whether the normal is outside the span of the basis (relative threshold 1e-10).
    fn is_independent(&mut self, c: &Constraint) -> bool {
        let (rest, original) = self.project(c);
        rest > 1e-10 * original
    }

    /// Adds the normal if it is independent of the basis; returns whether it was added.
    fn try_push(&mut self, c: &Constraint) -> bool {
        let (rest, original) = self.project(c);
        if rest > 1e-10 * original {
            self.vectors.extend(self.residual.iter().map(|x| x / rest));
            true
        } else {
            false
        }
    }

    /// Keeps the first `len` basis vectors.
    fn truncate(&mut self, len: usize) {
        self.vectors.truncate(len * self.n);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn projection_onto_a_box_is_the_clamp() {
        let g = Mat::<f64>::identity(3, 3);
        let z = [2.0, -3.0, 0.5];
        // minimise ½‖p − z‖² = ½pᵀp − zᵀp over [-1, 1]³, starting from the feasible 0.
        let lin: Vec<f64> = z.iter().map(|v| -v).collect();
        let mut cons = vec![];
        for i in 0..3 {
            cons.push(Constraint::single(i, 1.0, -1.0));
            cons.push(Constraint::single(i, -1.0, -1.0));
        }
        let mut p = [0.0; 3];
        solve_qp(&g, &lin, &cons, &mut p, &mut vec![]).unwrap();
        assert_eq!(p, [1.0, -1.0, 0.5]);
    }

    #[test]
    fn coupled_constraint_matches_the_hand_solution() {
        // min ½‖p − (1, −1)‖² s.t. p0 − p1 ≤ 1: the projection onto the half-plane is (0.5, −0.5).
        let g = Mat::<f64>::identity(2, 2);
        let cons = [Constraint::pair(0, -1.0, 1, 1.0, -1.0)];
        let mut p = [0.0, 0.0];
        solve_qp(&g, &[-1.0, 1.0], &cons, &mut p, &mut vec![]).unwrap();
        assert!(
            (p[0] - 0.5).abs() < 1e-15 && (p[1] + 0.5).abs() < 1e-15,
            "{p:?}"
        );
    }
}
