//! The convex QP of [`crate::optim::qp`],
//!
//!     minimise ½ pᵀ G p + gᵀ p   subject to  a_iᵀ p ≥ b_i,      H = G⁻¹ given,
//!
//! by the dual active-set method of Goldfarb & Idnani (Math. Programming 27, 1983), which needs no
//! feasible start: it begins at the unconstrained minimiser −H g and adds violated constraints one
//! at a time, keeping every iterate optimal for the constraints taken so far (dual feasible), until
//! none is violated. This is the MPC's phase 1: once a plan's polytope has general rows (linear
//! constraints coupling the inputs of a stage) the sequential clamp no longer gives a feasible
//! point for the primal method, and a slack phase-1 LP would need a second solver and a big-M
//! penalty. The dual method solves the Euclidean projection itself, exactly, with the factor
//! updates the primal method already has (range space: the reduced matrix A H Aᵀ of the active set
//! kept Cholesky-factored, the Gram–Schmidt basis of its normals for the dependence test), and it
//! proves infeasibility: a violated constraint whose normal lies in the span of the active normals
//! and that no active constraint can make way for (no positive dual direction) cannot be satisfied
//! together with them. Each added constraint raises the dual objective strictly, so the method is
//! finite; an iteration limit guards round-off.

use faer::{ColRef, Mat};

use crate::error::{Error, Result};
use crate::optim::qp::{amax, Constraint, NormalBasis, ReducedKkt};

/// The minimiser of the QP and its active set (indices into `constraints`, in the order they
/// entered). Fails with [`Error::InvalidArgument`] naming a constraint when the constraints admit
/// no point, with [`Error::Numerical`] if round-off stalls the method.
pub fn solve_qp_dual(
    h: &Mat<f64>,
    g: &[f64],
    constraints: &[Constraint],
) -> Result<(Vec<f64>, Vec<usize>)> {
    let n = g.len();
    let mut p: Vec<f64> = (h * ColRef::from_slice(g)).iter().map(|v| -v).collect();
    let norms: Vec<f64> = constraints.iter().map(Constraint::norm).collect();
    let mut working: Vec<usize> = Vec::new();
    // The multipliers of the working set, ≥ 0 throughout (dual feasibility).
    let mut lambda: Vec<f64> = Vec::new();
    let mut kkt = ReducedKkt::new(n);
    let mut basis = NormalBasis::new(n);
    let mut ha = vec![0.0; n];
    let mut step = vec![0.0; n];
    let max_iterations = 10 * (n + constraints.len()) + 100;
    let mut iterations = 0;
    loop {
        // The most violated constraint, measured as a distance (slack / ‖a‖).
        let scale = 1.0 + p.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let tol = 1e-12 * scale;
        let mut entering = None;
        let mut worst = -tol;
        for (i, c) in constraints.iter().enumerate() {
            if norms[i] == 0.0 {
                if c.rhs > tol {
                    return Err(infeasible(i, c, &[]));
                }
                continue;
            }
            let distance = c.slack(&p) / norms[i];
            if distance < worst && !working.contains(&i) {
                worst = distance;
                entering = Some(i);
            }
        }
        let Some(q) = entering else {
            return Ok((p, working));
        };
        let c = &constraints[q];
        let mut lambda_q = 0.0;
        loop {
            iterations += 1;
            if iterations > max_iterations {
                return Err(Error::Numerical(format!(
                    "qp (dual): no convergence in {max_iterations} iterations"
                )));
            }
            // H a_q, the dual direction r = (A H Aᵀ)⁻¹ A H a_q and the primal direction
            // z = H a_q − H Aᵀ r (the part of H a_q that leaves the active constraints alone).
            ha.iter_mut().for_each(|v| *v = 0.0);
            for &(i, a) in c.terms() {
                for (out, v) in ha.iter_mut().zip(h.col(i).iter()) {
                    *out += a * v;
                }
            }
            let mut r: Vec<f64> = working.iter().map(|&w| constraints[w].dot(&ha)).collect();
            kkt.solve(&mut r);
            let independent = basis.is_independent(c);
            let mut a_z = 0.0;
            if independent {
                step.copy_from_slice(&ha);
                kkt.add_ha_times(&r, -1.0, &mut step);
                a_z = c.dot(&step);
            }
            // The partial step: the first active multiplier to reach zero as λ_q grows.
            let r_tol = 1e-14 * (1.0 + r.iter().fold(0.0f64, |m, v| m.max(v.abs())));
            let mut partial = f64::INFINITY;
            let mut leaving = None;
            for (w, (&rw, &lw)) in r.iter().zip(&lambda).enumerate() {
                if rw > r_tol && lw / rw < partial {
                    partial = lw / rw;
                    leaving = Some(w);
                }
            }
            // The full step: the one that makes constraint q active.
            let full = if independent && a_z > 0.0 {
                (-c.slack(&p) / a_z).max(0.0)
            } else {
                f64::INFINITY
            };
            if full.is_infinite() && leaving.is_none() {
                return Err(infeasible(q, c, &working));
            }
            let t = full.min(partial);
            if t.is_finite() && independent {
                for (pi, si) in p.iter_mut().zip(&step) {
                    *pi += t * si;
                }
            }
            for (l, rw) in lambda.iter_mut().zip(&r) {
                *l = (*l - t * rw).max(0.0);
            }
            lambda_q += t;
            if full <= partial {
                kkt.push(h, constraints, &working, c)?;
                let added = basis.try_push(c);
                debug_assert!(added);
                working.push(q);
                lambda.push(lambda_q);
                break;
            }
            let w = leaving.expect("a finite partial step has a leaving constraint");
            working.remove(w);
            lambda.remove(w);
            kkt.remove(w);
            basis.truncate(w);
            for &ci in &working[w..] {
                let kept = basis.try_push(&constraints[ci]);
                debug_assert!(kept);
            }
        }
        debug_assert!(amax(ColRef::from_slice(&p)).is_finite());
    }
}

fn infeasible(q: usize, c: &Constraint, working: &[usize]) -> Error {
    Error::InvalidArgument(format!(
        "the constraints admit no point: constraint {q} (aᵀp ≥ {}) cannot hold together with \
         constraints {working:?}",
        c.rhs
    ))
}
