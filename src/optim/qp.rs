//! A dense convex QP solver for the small problems of MPC plans (tens to a few hundred variables):
//!
//!     minimise ½ pᵀ G p + gᵀ p   subject to  a_iᵀ p ≥ b_i,
//!
//! G symmetric positive definite and given through its inverse H, by the primal active-set method
//! (Nocedal & Wright, Alg. 16.3) from a feasible start, each equality subproblem solved in range
//! space (only a |W| × |W| system per iteration). Most constraints touch one or two variables
//! (box and rate limits) and are stored inline; general rows (linear constraints coupling the
//! inputs of a stage) are stored by their non-zeros. A start that is not feasible (general rows
//! are not satisfied by clamping) is the job of the dual method of [`crate::optim::qp_dual`],
//! which shares the factor updates below. The working set's reduced matrix A H Aᵀ is
//! kept Cholesky-factored and updated as constraints enter (a row appended) and leave (a row
//! deleted, a rank-one update), and the independence test of a blocking constraint projects onto
//! a Gram–Schmidt basis kept alongside, so an iteration costs O(n² + n|W| + |W|²) rather than a
//! refactorisation. The answer is exact up to the round-off of the KKT solves, which makes it both
//! the exact Euclidean projection (G = I) and the quasi-Newton subproblem solver. Storage is faer;
//! the factor updates are written here (faer offers rank-r updates, not row insertion/deletion).

use faer::linalg::solvers::Solve;
use std::sync::Arc;

use faer::{Col, ColRef, Mat, Side};

use crate::error::{Error, Result};

/// aᵀp ≥ b. Box and rate limits, the bulk of every plan's polytope, have one or two non-zeros and
/// are stored inline (no allocation, no indirection on the hot path); a general row (a linear
/// constraint coupling several inputs of a stage) is shared behind an `Arc`, so the shifted copies
/// the SQP makes every iteration cost a reference count, not a row.
#[derive(Debug, Clone, PartialEq)]
pub struct Constraint {
    /// The one or two non-zeros of an inline row; unused for a general row.
    inline: [(usize, f64); 2],
    /// The inline count (1 or 2), or 0 for a general row.
    count: usize,
    row: Option<Arc<[(usize, f64)]>>,
    pub rhs: f64,
}

impl Constraint {
    pub fn single(i: usize, a: f64, rhs: f64) -> Self {
        Constraint {
            inline: [(i, a), (0, 0.0)],
            count: 1,
            row: None,
            rhs,
        }
    }

    pub fn pair(i: usize, a: f64, j: usize, b: f64, rhs: f64) -> Self {
        Constraint {
            inline: [(i, a), (j, b)],
            count: 2,
            row: None,
            rhs,
        }
    }

    /// A general row Σ a_i p_i ≥ rhs from its (index, coefficient) terms (an index may not
    /// repeat; zero coefficients may be left out).
    pub fn row(terms: Vec<(usize, f64)>, rhs: f64) -> Self {
        Constraint {
            inline: [(0, 0.0); 2],
            count: 0,
            row: Some(terms.into()),
            rhs,
        }
    }

    /// The non-zeros (index, coefficient) of a.
    #[inline(always)]
    pub fn terms(&self) -> &[(usize, f64)] {
        match &self.row {
            None => &self.inline[..self.count],
            Some(row) => row,
        }
    }

    #[inline]
    pub fn dot(&self, p: &[f64]) -> f64 {
        self.terms().iter().map(|&(i, a)| a * p[i]).sum()
    }

    /// How far the constraint is satisfied (≥ 0 when feasible).
    #[inline]
    pub fn slack(&self, p: &[f64]) -> f64 {
        self.dot(p) - self.rhs
    }

    /// ‖a‖₂.
    pub fn norm(&self) -> f64 {
        self.terms().iter().map(|(_, a)| a * a).sum::<f64>().sqrt()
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
    let mut kkt = ReducedKkt::new(n);
    for (w, &ci) in working.iter().enumerate() {
        in_working[ci] = true;
        kkt.push(h, constraints, &working[..w], &constraints[ci])?;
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
        let (step, multipliers) = kkt.equality_qp(h, &grad, constraints, working);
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
                    kkt.remove(w);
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
                    kkt.push(h, constraints, working, &constraints[i])?;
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

pub(crate) fn amax(c: ColRef<'_, f64>) -> f64 {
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
        for &(i, a) in c.terms() {
            out[i] += l * a;
        }
    }
    out
}

/// The range-space KKT system of the working set, kept factored as constraints enter and leave:
/// the columns H a_w and the Cholesky factor L of the reduced matrix A H Aᵀ (|W| × |W|, working
/// order). Adding a constraint appends a row to L (one triangular solve, O(|W|²)); removing one
/// deletes its row and column and restores the trailing block by a rank-one update (O(|W|²));
/// neither refactors, and H Aᵀ is formed once per constraint, not once per iteration.
/// Public (hidden) only so that `tests/suite/unit/optim_qp.rs` can check the factor updates.
#[doc(hidden)]
pub struct ReducedKkt {
    n: usize,
    /// H a_w for each working constraint, one length-n column after another.
    ha: Vec<f64>,
    /// The lower factor in the leading |W| × |W| block (|W| ≤ n: the normals are independent).
    l: Mat<f64>,
    m: usize,
}

impl ReducedKkt {
    pub fn new(n: usize) -> Self {
        ReducedKkt {
            n,
            ha: Vec::with_capacity(n * n),
            l: Mat::zeros(n, n),
            m: 0,
        }
    }

    /// How many constraints the factor holds.
    pub fn len(&self) -> usize {
        self.m
    }

    /// Whether the factor holds no constraint.
    pub fn is_empty(&self) -> bool {
        self.m == 0
    }

    /// Entry (r, c) of the lower factor L of A H Aᵀ (r, c < [`ReducedKkt::len`]).
    pub fn factor(&self, r: usize, c: usize) -> f64 {
        self.l[(r, c)]
    }

    /// Appends constraint c after the working constraints `working` (the current factor's order).
    #[inline]
    pub fn push(
        &mut self,
        h: &Mat<f64>,
        constraints: &[Constraint],
        working: &[usize],
        c: &Constraint,
    ) -> Result<()> {
        let (n, m) = (self.n, self.m);
        debug_assert_eq!(working.len(), m);
        let start = self.ha.len();
        self.ha.resize(start + n, 0.0);
        for &(i, a) in c.terms() {
            for (out, v) in self.ha[start..].iter_mut().zip(as_slice(h.col(i))) {
                *out += a * v;
            }
        }
        let ha_new = &self.ha[start..];
        // Row m of L: L[..m, ..m] x = (a_k H a_new)_k, then the pivot from the diagonal entry.
        let mut pivot = c.dot(ha_new);
        for k in 0..m {
            let mut x = constraints[working[k]].dot(ha_new);
            for j in 0..k {
                x -= self.l[(k, j)] * self.l[(m, j)];
            }
            x /= self.l[(k, k)];
            self.l[(m, k)] = x;
            pivot -= x * x;
        }
        if pivot.is_nan() || pivot <= 0.0 {
            self.ha.truncate(start);
            return Err(Error::Numerical("qp: singular reduced KKT system".into()));
        }
        self.l[(m, m)] = pivot.sqrt();
        self.m += 1;
        Ok(())
    }

    /// Removes the w-th working constraint: with L = [L₁₁ 0 0; l₂₁ᵀ d 0; L₃₁ l₃₂ L₃₃], the factor
    /// without row and column w is [L₁₁ 0; L₃₁ L̃₃₃] where L̃₃₃ L̃₃₃ᵀ = L₃₃ L₃₃ᵀ + l₃₂ l₃₂ᵀ.
    #[inline]
    pub fn remove(&mut self, w: usize) {
        let (n, m) = (self.n, self.m);
        self.ha.drain(w * n..(w + 1) * n);
        let mut v: Vec<f64> = (w + 1..m).map(|i| self.l[(i, w)]).collect();
        for i in w + 1..m {
            for j in 0..i {
                if j != w {
                    let to = if j < w { j } else { j - 1 };
                    self.l[(i - 1, to)] = self.l[(i, j)];
                }
            }
            self.l[(i - 1, i - 1)] = self.l[(i, i)];
        }
        for j in 0..m {
            self.l[(m - 1, j)] = 0.0;
        }
        self.m -= 1;
        // The rank-one update of the trailing block by Givens-like rotations (Golub & Van Loan
        // §6.5.4), which keeps its diagonal positive.
        for (k, kk) in (w..self.m).enumerate() {
            let diagonal = self.l[(kk, kk)];
            let r = diagonal.hypot(v[k]);
            let (cos, sin) = (r / diagonal, v[k] / diagonal);
            self.l[(kk, kk)] = r;
            for (i, ii) in (k + 1..v.len()).zip(kk + 1..self.m) {
                let lik = (self.l[(ii, kk)] + sin * v[i]) / cos;
                self.l[(ii, kk)] = lik;
                v[i] = cos * v[i] - sin * lik;
            }
        }
    }

    /// L Lᵀ x = b in place.
    #[inline]
    pub(crate) fn solve(&self, b: &mut [f64]) {
        let m = self.m;
        for i in 0..m {
            let mut x = b[i];
            for j in 0..i {
                x -= self.l[(i, j)] * b[j];
            }
            b[i] = x / self.l[(i, i)];
        }
        for i in (0..m).rev() {
            let mut x = b[i];
            for j in i + 1..m {
                x -= self.l[(j, i)] * b[j];
            }
            b[i] = x / self.l[(i, i)];
        }
    }

    /// Adds Σ_w coefficients_w · H a_w to `out`.
    #[inline]
    pub(crate) fn add_ha_times(&self, coefficients: &[f64], scale: f64, out: &mut [f64]) {
        for (column, &c) in self.ha.chunks_exact(self.n).zip(coefficients) {
            for (o, v) in out.iter_mut().zip(column) {
                *o += scale * c * v;
            }
        }
    }

    /// min ½ sᵀGs + gradᵀs s.t. a_iᵀ s = 0 (i in working), with H = G⁻¹, by the range-space
    /// method: (A H Aᵀ) λ = A H grad, s = H (Aᵀλ − grad).
    fn equality_qp(
        &self,
        h: &Mat<f64>,
        grad: &Col<f64>,
        constraints: &[Constraint],
        working: &[usize],
    ) -> (Col<f64>, Vec<f64>) {
        let mut step = -(h * grad);
        if self.m == 0 {
            return (step, Vec::new());
        }
        let step_slice = step
            .as_mut()
            .try_as_col_major_mut()
            .expect("owned faer columns are contiguous")
            .as_slice_mut();
        // A H grad = −A step at this point.
        let mut lambda: Vec<f64> = working
            .iter()
            .map(|&ci| -constraints[ci].dot(step_slice))
            .collect();
        self.solve(&mut lambda);
        self.add_ha_times(&lambda, 1.0, step_slice);
        // Iterative refinement: an ill-conditioned H (a quasi-Newton model under a growing
        // penalty) leaves A·step visibly non-zero, and a step that leaves its own working set lets
        // dependent constraints block it and the method cycle. Two corrections restore A·step = 0
        // to round-off.
        for _ in 0..2 {
            let mut residual: Vec<f64> = working
                .iter()
                .map(|&ci| constraints[ci].dot(step_slice))
                .collect();
            let step_max = step_slice.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            if residual.iter().fold(0.0f64, |m, v| m.max(v.abs())) <= 1e-15 * step_max {
                break;
            }
            self.solve(&mut residual);
            self.add_ha_times(&residual, -1.0, step_slice);
            for (l, c) in lambda.iter_mut().zip(&residual) {
                *l -= c;
            }
        }
        (step, lambda)
    }
}

/// An orthonormal basis of the working set's normals, by Gram–Schmidt in working-set order, kept
/// up to date as constraints enter and leave (one O(|W|·n) projection per test), so the
/// independence test of a blocking candidate no longer rebuilds the basis of the whole working set.
pub(crate) struct NormalBasis {
    n: usize,
    /// |W| vectors of length n, row after row.
    vectors: Vec<f64>,
    residual: Vec<f64>,
}

impl NormalBasis {
    pub(crate) fn new(n: usize) -> Self {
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
        for &(i, a) in c.terms() {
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
    #[inline]
    pub(crate) fn is_independent(&mut self, c: &Constraint) -> bool {
        let (rest, original) = self.project(c);
        rest > 1e-10 * original
    }

    /// Adds the normal if it is independent of the basis; returns whether it was added.
    #[inline]
    pub(crate) fn try_push(&mut self, c: &Constraint) -> bool {
        let (rest, original) = self.project(c);
        if rest > 1e-10 * original {
            self.vectors.extend(self.residual.iter().map(|x| x / rest));
            true
        } else {
            false
        }
    }

    /// Keeps the first `len` basis vectors.
    #[inline]
    pub(crate) fn truncate(&mut self, len: usize) {
        self.vectors.truncate(len * self.n);
    }
}
