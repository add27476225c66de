//! A dense convex QP solver for the small problems of MPC plans (tens to a few hundred variables):
//!
//!     minimise ½ pᵀ G p + gᵀ p   subject to  a_iᵀ p ≥ b_i,
//!
//! G symmetric positive definite, by the primal active-set method (Nocedal & Wright, Alg. 16.3)
//! from a feasible start. Each constraint touches at most two variables (box and rate limits), so
//! they are stored sparsely. The answer is exact up to the round-off of the KKT solves, which makes
//! it both the exact Euclidean projection (G = I) and the quasi-Newton subproblem solver.

use nalgebra::{DMatrix, DVector};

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
        self.terms[..self.count].iter().map(|&(i, a)| a * p[i]).sum()
    }

    /// How far the constraint is satisfied (≥ 0 when feasible).
    pub fn slack(&self, p: &[f64]) -> f64 {
        self.dot(p) - self.rhs
    }
}

/// Solves the QP from the feasible point `p` (overwritten with the solution). Returns the number
/// of active-set iterations. Fails if `p` is infeasible or the iteration limit is hit (cycling).
pub fn solve_qp(
    g_matrix: &DMatrix<f64>,
    g: &[f64],
    constraints: &[Constraint],
    p: &mut [f64],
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
    let mut working: Vec<usize> = constraints
        .iter()
        .enumerate()
        .filter(|(_, c)| c.slack(p).abs() <= feasibility_tol)
        .map(|(i, _)| i)
        .collect();
    // Drop linearly dependent active constraints (e.g. a box and a rate bound on the same entry):
    // keep the first of each dependent group so the KKT matrix stays non-singular.
    working = independent_subset(constraints, &working, n);

    let max_iterations = 10 * (n + constraints.len()) + 100;
    for iteration in 0..max_iterations {
        // Gradient at p: G p + g.
        let pv = DVector::from_column_slice(p);
        let grad = g_matrix * &pv + DVector::from_column_slice(g);
        let (step, multipliers) = equality_qp(g_matrix, &grad, constraints, &working)?;
        let step_norm = step.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        if step_norm <= 1e-14 * scale {
            // Stationary on the working set: optimal if every multiplier is non-negative.
            let most_negative = multipliers
                .iter()
                .enumerate()
                .min_by(|a, b| a.1.total_cmp(b.1))
                .filter(|(_, &l)| l < -1e-12 * (1.0 + grad.amax()));
            match most_negative {
                None => return Ok(iteration),
                Some((w, _)) => {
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
                let limit = c.slack(p).max(0.0) / -a_step;
                if limit < alpha {
                    alpha = limit;
                    blocking = Some(i);
                }
            }
        }
        for (pi, si) in p.iter_mut().zip(step.iter()) {
            *pi += alpha * si;
        }
        if let Some(i) = blocking {
            working.push(i);
            working = independent_subset(constraints, &working, n);
        }
    }
    Err(Error::Numerical(format!(
        "qp: no convergence in {max_iterations} active-set iterations"
    )))
}

/// min ½ sᵀGs + gradᵀs s.t. a_iᵀ s = 0 (i in working): the step and the multipliers λ of
/// G s + grad = Σ λ_i a_i.
fn equality_qp(
    g_matrix: &DMatrix<f64>,
    grad: &DVector<f64>,
    constraints: &[Constraint],
    working: &[usize],
) -> Result<(DVector<f64>, Vec<f64>)> {
    let n = grad.len();
    let m = working.len();
    let mut kkt = DMatrix::<f64>::zeros(n + m, n + m);
    kkt.view_mut((0, 0), (n, n)).copy_from(g_matrix);
    for (w, &ci) in working.iter().enumerate() {
        let c = &constraints[ci];
        for &(i, a) in &c.terms[..c.count] {
            kkt[(i, n + w)] = -a;
            kkt[(n + w, i)] = -a;
        }
    }
    let mut rhs = DVector::<f64>::zeros(n + m);
    rhs.rows_mut(0, n).copy_from(&(-grad));
    let solution = kkt
        .lu()
        .solve(&rhs)
        .ok_or_else(|| Error::Numerical("qp: singular KKT system".into()))?;
    let step = solution.rows(0, n).into_owned();
    let multipliers = solution.rows(n, m).iter().copied().collect();
    Ok((step, multipliers))
}

/// A linearly independent subset of the given constraints' normals (Gram–Schmidt on the dense
/// normals; n is small).
fn independent_subset(constraints: &[Constraint], candidates: &[usize], n: usize) -> Vec<usize> {
    let mut basis: Vec<Vec<f64>> = Vec::new();
    let mut kept = Vec::new();
    for &ci in candidates {
        let c = &constraints[ci];
        let mut v = vec![0.0; n];
        for &(i, a) in &c.terms[..c.count] {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn projection_onto_a_box_is_the_clamp() {
        let g = DMatrix::<f64>::identity(3, 3);
        let z = [2.0, -3.0, 0.5];
        // minimise ½‖p − z‖² = ½pᵀp − zᵀp over [-1, 1]³, starting from the feasible 0.
        let lin: Vec<f64> = z.iter().map(|v| -v).collect();
        let mut cons = vec![];
        for i in 0..3 {
            cons.push(Constraint::single(i, 1.0, -1.0));
            cons.push(Constraint::single(i, -1.0, -1.0));
        }
        let mut p = [0.0; 3];
        solve_qp(&g, &lin, &cons, &mut p).unwrap();
        assert_eq!(p, [1.0, -1.0, 0.5]);
    }

    #[test]
    fn coupled_constraint_matches_the_hand_solution() {
        // min ½‖p − (1, −1)‖² s.t. p0 − p1 ≤ 1: the projection onto the half-plane is (0.5, −0.5).
        let g = DMatrix::<f64>::identity(2, 2);
        let cons = [Constraint::pair(0, -1.0, 1, 1.0, -1.0)];
        let mut p = [0.0, 0.0];
        solve_qp(&g, &[-1.0, 1.0], &cons, &mut p).unwrap();
        assert!((p[0] - 0.5).abs() < 1e-15 && (p[1] + 0.5).abs() < 1e-15, "{p:?}");
    }
}
